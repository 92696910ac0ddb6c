"""sparseworld.bench: latency and memory benchmarks in the layout of the paper's efficiency table."""
