"""The depth network and vanishing-point heading service (`depth`, `heading`)."""
