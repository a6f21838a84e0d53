"""The ask half: query_near / query_path / prepare_store over the ordered, concurrent, cached query engine."""
