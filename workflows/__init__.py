"""Built-in scenes and the synthetic phantoms they use."""
