"""Security primitives: passwords, tokens, keys, envelope encryption, TLS material, audit chain.

Standard constructions only (argon2id, EdDSA JWTs, HMAC-SHA256, AES-256-GCM, X.509 from the
``cryptography`` package); nothing home-made.
"""
