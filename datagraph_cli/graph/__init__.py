"""The datagraph itself: the store on disk (write, load, validate) and its traversal (query orders, routes)."""
