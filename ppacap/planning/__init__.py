"""View planning: the PPA objective, actor models and the planners (the paper's Sections III-IV)."""
