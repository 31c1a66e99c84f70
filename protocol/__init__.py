"""Wire protocol: key expressions, messages and codecs, Zenoh transport adapter."""
