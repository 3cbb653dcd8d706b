"""Dataset readers: posed image sequences in, lazily loaded frames out."""
