"""Small shared utilities (registries) with no model or data dependencies."""
