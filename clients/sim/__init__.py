"""LIBERO / LIBERO-PRO simulation client (environments, episode runner, rollout collection, report)."""
