"""Sessions: recording, reading, replay."""
