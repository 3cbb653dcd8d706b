"""The Embedding Pose Graph: nodes, edges, embeddings and their file storage."""
