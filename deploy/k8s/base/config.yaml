# Deploy wiring read by `att serve` (as in docker-compose.yml): empty ATT_CHECKPOINT / ATT_BUNDLE serve the offline
# tiny SmolVLA and the bootstrap bundle that the att-bootstrap Job builds into the att-cache volume; set both to
# paths inside that volume to serve a real checkpoint and calibration.
apiVersion: v1
kind: ConfigMap
metadata:
  name: att-config
data:
  HF_HUB_OFFLINE: "1"
  ATT_CACHE_DIR: /var/cache/att
  ATT_CHECKPOINT: ""
  ATT_BUNDLE: ""
  # the gateway's run-time monitor: a bundle from `att calibrate --monitor` (a path in the att-cache volume); empty:
  # none. ATT_ON_ALARM: what an alarm does, stop (the episode ends with Abstain), think or log
  ATT_MONITOR_BUNDLE: ""
  ATT_ON_ALARM: stop
  # the libraries' own caches (torch, Hugging Face) go to the writable /tmp, not the read-only root filesystem
  HOME: /tmp
  MUJOCO_GL: egl
  PYOPENGL_PLATFORM: egl
