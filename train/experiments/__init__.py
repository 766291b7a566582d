"""Layer 5: the paper's experiments: Table I / II and the generalisation tables, and their challenge table."""
