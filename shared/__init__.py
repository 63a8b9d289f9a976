"""Code that two or more telemed services need: records, security, (later) vision, codecs, protocol.

The shared package imports no service; services import it.
"""
