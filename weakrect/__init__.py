"""weakrect: weak rectification of handheld video for self-supervised depth training."""

__version__ = "0.1.0"
