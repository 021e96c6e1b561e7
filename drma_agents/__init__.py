"""LLM agents of the DRMA robot."""
