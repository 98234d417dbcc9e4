"""Figures (matplotlib's Figure API, no pyplot state): report holds the one figure helper and
the single-follower figures (the paper's), formation the formation figures, montecarlo a
campaign's histograms and maps."""
