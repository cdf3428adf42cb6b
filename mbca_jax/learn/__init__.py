"""The learning pieces: the actors, critic and learned models (`networks`), observation and
value normalisation, PPO's losses and GAE (`ppo`), the policies acting in the envs (`rollout`)
and the state a run carries (`train_state`)."""
