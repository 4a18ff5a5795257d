"""What a run reports: labels per observation and category, visibility, failures."""
