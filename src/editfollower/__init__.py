"""editfollower: tunable, data-driven car-following models with a discourtesy knob (EditFollower)."""

from editfollower.core.errors import DataError, EditFollowerError, NoEventsError, SchemaError
from editfollower.core.types import Event

__version__ = "0.1.0"

__all__ = ["DataError", "EditFollowerError", "Event", "NoEventsError", "SchemaError", "__version__"]
