"""Job queue (the jobs table), runners per job kind, workers and executors."""
