"""Vision side of bsdpipe: panorama ingest (4 crops per panorama), street-view rendering
from the map, and CNN classifiers DETECT_JUNC / DETECT_BGAP that estimate BSDs from crops.

Modules: ``config`` (dataclasses, render presets), ``panorama`` (ingest, crop geometry,
snapping), ``render`` (panoramas rendered from map + graph), ``classify`` (torch nets,
training, estimated BSDs)."""
