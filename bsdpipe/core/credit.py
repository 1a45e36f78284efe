"""The credit every output derived from OpenStreetMap carries (ODbL 1.0, section 4.3)."""

#: the attribution itself (metadata fields, stage info)
OSM_ATTRIBUTION = "(c) OpenStreetMap contributors, ODbL 1.0"
#: a line under a table, a report or a figure
OSM_CREDIT = f"Map data {OSM_ATTRIBUTION}"
