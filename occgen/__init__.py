"""occgen: training and evaluation data for active perception in face recognition under occlusion."""

__version__ = "0.1.0"
