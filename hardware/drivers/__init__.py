"""Real device drivers, each an optional extra imported only when its driver is asked for:
``flexiv`` (Flexiv Rizon arms through ``flexivrdk``) and ``realsense`` (Intel RealSense
through ``pyrealsense2``). Thin adapters onto ``hardware.robot``'s protocols."""
