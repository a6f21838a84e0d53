"""Pictures: the views of a node that an LMM sees, and the map of a store."""
