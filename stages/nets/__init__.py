"""The GSVisLoc network: point ops, KPConv scene encoder, image encoder, attention, matching (no file I/O)."""
