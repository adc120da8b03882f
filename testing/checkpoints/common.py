"""What the SmolVLA and pi0 fixtures share: LIBERO's shapes, the tokenizer corpus, features and statistics."""

from __future__ import annotations

LIBERO_CAMERAS = ("image", "wrist_image")
LIBERO_STATE_DIM = 8
LIBERO_ACTION_DIM = 7

# A small corpus so the BPE tokenizer knows the words of LIBERO instructions and of the Think prompt.
CORPUS = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the alphabet soup and place it in the basket",
    "put the wine bottle on top of the cabinet",
    "open the middle drawer of the cabinet",
    "turn on the stove and put the moka pot on it",
    "put both the cream cheese box and the butter in the basket",
    "push the plate to the front of the stove",
    "You are the reasoning module of a robot. The task is: Look at the image and answer in this format:",
    "Objects: [color, type] of relevant objects Target: the object the task refers to Steps: list of task subgoals",
    "Be concrete and brief. Do not add anything else. Plan: User: Assistant:",
    "red green blue white yellow orange brown ketchup tomato sauce milk salad dressing bbq orange juice",
    "0 1 2 3 4 5 6 7 8 9 . , : ; [ ] ( ) - ' \"",
]


def dataset_stats(state_dim: int, action_dim: int) -> dict:
    """Normalisation statistics standing in for a dataset's (zero mean; actions within [-1, 1])."""
    import torch

    return {
        "observation.state": {
            "mean": torch.zeros(state_dim),
            "std": torch.ones(state_dim),
            "min": -torch.ones(state_dim),
            "max": torch.ones(state_dim),
        },
        "action": {
            "mean": torch.zeros(action_dim),
            "std": torch.full((action_dim,), 0.5),
            "min": -torch.ones(action_dim),
            "max": torch.ones(action_dim),
        },
    }


def policy_features(cameras: tuple[str, ...], image_hw: tuple[int, int], state_dim: int, action_dim: int):
    """lerobot input (cameras, state) and output (action) features of a policy config."""
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {
        f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw))
        for c in cameras
    }
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs
