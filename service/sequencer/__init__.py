"""The sequencer: a plan is data, steps are small and typed, one engine runs them."""
