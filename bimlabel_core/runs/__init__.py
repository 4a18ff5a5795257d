"""What a run needs around the stages: the pre-flight check of every input, one run per output folder."""
