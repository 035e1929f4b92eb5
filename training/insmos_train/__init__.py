"""InsMOS training sidecar (reference implementation of the method)."""
