"""Review in the viewers robotics engineers use: a store and its answers as a scene (``scene``),
written as an MCAP of Foxglove's schemas (``foxglove``)."""
