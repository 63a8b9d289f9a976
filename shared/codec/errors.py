"""The codec's one error type: a bitstream or an image the codecs refuse.

Every codec module raises it (:mod:`shared.codec.lossless` re-exports it, where it was
first defined, so ``from shared.codec.lossless import CodecError`` keeps working).
"""

from __future__ import annotations

from shared.errors import InputError


class CodecError(InputError):
    """A bitstream or an image the codec refuses (the message says why)."""
