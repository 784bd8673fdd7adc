"""Files crhil writes and reads: plan files and run logs (MCAP), Foxglove scenes."""
