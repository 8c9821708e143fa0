"""The depth network and vanishing-point heading service (`depth`, `heading`); lands with issue #4."""
