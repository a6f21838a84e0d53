"""The build half: a log's scans -> KISS-ICP odometry -> places and edges -> a store."""
