"""Image and text encoders behind one plugin interface."""
