"""The lowest layer: errors, event types, definitions, physics, discourtesy, files, statistics."""
