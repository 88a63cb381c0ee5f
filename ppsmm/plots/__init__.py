"""Figures and videos: bar charts, curves, the steering figure, base runs compared, episode videos."""
