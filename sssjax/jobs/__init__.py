"""Jobs: one orchestration place per CLI verb (read files, call pure functions, write files)."""
