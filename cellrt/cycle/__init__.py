"""The forming cycle: its decisions (controller.py)."""
