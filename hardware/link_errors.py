"""The serial link's errors, in a module of their own so that they import without pyserial: the
CLI maps them by type (docs/errors.md) whether or not the ``hil`` extra is installed.
``hardware.link`` re-exports them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from fmus.common.errors import MorphsurfError

if TYPE_CHECKING:
    from .protocol import Reject

__all__ = ["LinkError", "LinkTimeout", "HandshakeError", "InvalidCommand", "BoardReset", "BoardRejected",
           "BoardFault"]


class LinkError(MorphsurfError, OSError):
    """The board could not be reached or answered nonsense."""


class LinkTimeout(LinkError):
    """No valid reply within the timeout, after all retries."""


class HandshakeError(LinkError):
    """The board answered PING but follows another protocol or spec."""


class InvalidCommand(MorphsurfError, ValueError):
    """A command this side refuses to send (NaN or infinite height); nothing was sent."""


class BoardReset(LinkError):
    """The board rebooted since the handshake (its boot identifier changed): its targets are
    the safe level again and the command in flight may not have been applied.

    ``reply`` is the message that revealed it (already counted); the link has adopted the new
    boot identifier, so the next request goes through.
    """

    def __init__(self, old: int, new: int, reply=None):
        self.old, self.new, self.reply = old, new, reply
        super().__init__(f"board rebooted behind the port (boot id {old} -> {new}): "
                         "its targets are the safe level, the last command may be lost")


class BoardRejected(LinkError):
    """The firmware refused a well-formed command (e.g. NOT_FLAT); nothing moved."""

    def __init__(self, reject: Reject):
        self.reject = reject
        if reject.reason_name == "LAW":
            from .lawspec import law_detail_name
            detail = f": {law_detail_name(reject.detail)}"
        else:
            detail = f", cell {reject.detail}" if reject.detail != 0xFF else ""
        super().__init__(f"board rejected the frame: {reject.reason_name}{detail}")


class BoardFault(LinkError):
    """The board sent a STATUS, LAW_ACK or LAW_OUTPUT that no working board can send (heights
    beyond the stroke, an actuator clamped low and high at once, a counter that went back or
    jumped, a law mode the protocol does not define): its state is not to be trusted. ``reply``
    is the reply as received, ``why`` what is impossible about it."""

    def __init__(self, why: str, reply):
        self.why, self.reply = why, reply
        super().__init__(f"board fault: impossible {getattr(reply, 'NAME', 'reply')} ({why})")
