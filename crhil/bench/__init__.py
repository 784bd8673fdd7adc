"""Benchmarks behind ``crhil bench``: medians measured side by side in one run."""
