"""Drive Anywhere Lab service: REST API, database, job queue, orchestrator."""
