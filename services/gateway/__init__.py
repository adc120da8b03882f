"""Gateway service: the episode API (StartEpisode / Step / EndEpisode) robot controllers call."""
