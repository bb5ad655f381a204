"""k-means tokenizers and the deterministic route-level split."""
