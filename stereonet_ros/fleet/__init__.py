"""Many bags on a Ray cluster (stereonet_fleet): above bag/, and the only importer of ray."""
