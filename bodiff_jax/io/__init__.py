"""Files in and out: exporters (BVH, glTF, ...), animations, conversion of official weights
and atomic file writes."""
