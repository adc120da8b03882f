"""Router service: the MLP decision over u (paper Eq. 5-6) and the once-per-episode Think orchestration."""
