"""File I/O: capture sessions, images, datasets, reports (the impure layer of sssjax)."""
