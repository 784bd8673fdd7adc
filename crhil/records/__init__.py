"""Files crhil writes and reads (MCAP): plans, runs. All file I/O of records lives here."""
