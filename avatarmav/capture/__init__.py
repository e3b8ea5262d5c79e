"""Capture: a portrait video into a tracked dataset (crop, matte, landmarks, face tracking), and the built-in
talking clip."""
