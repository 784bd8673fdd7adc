"""Problems bundled with crhil (copies of plans/*.toml, checked equal by a test)."""
