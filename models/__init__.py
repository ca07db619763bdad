"""Plant models with their known parts, references and ground truths."""
