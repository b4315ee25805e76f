"""The figures and the judges: accuracy, safety and controllability metrics; the knob aims."""
