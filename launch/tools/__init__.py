"""Tools around runs: the paper's figures, sweeps, replays and benchmarks."""
