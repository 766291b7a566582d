"""Layer 4: scoring a run: ADE/FDE reports, pictures, challenge submissions."""
