"""Tools over finished outputs: pictures and verification."""
