"""The bundled synthetic motion set: the generator (motion_set) and its parts (plan,
channels, body, pose, rig)."""
