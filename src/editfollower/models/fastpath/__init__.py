"""The fast paths of the models that have them: one module per model, registered by that model's module in the
registry of :mod:`editfollower.core.fastpath`. They import no model (only the state types, for annotations)."""
