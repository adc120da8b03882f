"""Scoring service: per-detector scores and the score vector u (paper Eq. 4) of embeddings, from a bundle."""
