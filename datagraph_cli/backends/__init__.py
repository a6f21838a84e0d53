"""What answers a question about one node: the builtin geometric analyst and OpenAI-compatible LMM servers."""
