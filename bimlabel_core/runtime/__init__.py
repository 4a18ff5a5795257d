"""What a labelling process runs on: kernel threads, malloc arenas, numba start, scratch memory."""
