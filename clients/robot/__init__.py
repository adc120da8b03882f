"""SO-ARM 101 hardware client: a lerobot follower arm with OpenCV cameras, driven through the gateway."""
