"""Looking at runs: evaluation, plots, renders, per-agent credit over a rollout, the learned
credit against the simulator's, and loading a run's files (`loading`)."""
