"""A base for test doubles that wrap a real LiberoEpisodeEnv and record what the runner does with it."""

from __future__ import annotations

from typing import Any


class WrappedEnv:
    """Delegates every attribute it lacks to the wrapped env; ``seed`` (set by the runner) goes to it too."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "seed":
            self.env.seed = value
        else:
            super().__setattr__(name, value)
