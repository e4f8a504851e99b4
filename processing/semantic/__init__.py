"""Semantic segmentation of site and facade scans (issue 4).

``classes`` holds the class tables, ``scenes`` the generator of labelled
scanned scenes, ``data`` the preparation of labelled training samples.
"""
