"""The geometry layer: what a node's point cloud shows, in numbers."""
