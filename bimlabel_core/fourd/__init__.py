"""4D state: the schedule, the as-built status (given, or detected from the SfM points), element states."""
