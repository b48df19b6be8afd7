"""Long-running services (the league service)."""
