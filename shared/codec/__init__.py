"""The seed's codecs (section 4): the lossless ROI coder and its range coder.

``rangecoder``: adaptive binary range coder (numba); ``planecoder``: prediction, context
correction, mapping and coding of one sample plane; ``masks``: ROI shapes and their bitmap
coder; ``lossless``: the bitstream (header, ROI, colour transform, checksum); ``cli``:
``telemed codec``.
"""
