"""The flight stack from Python: its messages as ctypes structures (``quadstack.messages``,
generated from ipc-types by ``flightctl schema --python``), for iceoryx2's Python bindings
(``iceoryx2==0.10.0``, the crate's version) and for reading recordings."""

from . import messages
from .messages import LAYOUT_VERSION, TOPICS

__all__ = ["messages", "LAYOUT_VERSION", "TOPICS"]
