"""Training data: windows, track caches, replay buffers and sources."""
