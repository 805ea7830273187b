"""Sessions: recording (recorder), reading back without trusting the files (files, reader),
listing a sessions folder damaged folders included (listing), replay and playback."""
