"""HTTP API: one router per resource, shared dependencies, problem+json errors."""
