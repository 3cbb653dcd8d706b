"""The paper's evaluation: Recall@K, baselines, redundancy and size tables."""
