"""Datasets: the embedded procedural scenes and readers for 3D60, Stanford2D3D, Matterport3D."""
