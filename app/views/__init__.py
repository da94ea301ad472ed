"""Qt views of the window: image views, the Open3D viewport, replay bar, source and record panels."""
