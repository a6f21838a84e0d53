"""Serving datagraph stores to programs: ``tools`` (the datagraph as tools an agent calls: places,
routes, answers; plain JSON) and ``mcp`` (those tools over the Model Context Protocol)."""
