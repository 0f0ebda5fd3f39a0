"""The bottom layer: errors, shape checks and the data model (local features, codebooks,
localization results, config serialisation). It imports nothing else of FuseLoc; storage/
builds on it alone, pipeline/ on both, jobs/ and serving/ on top."""
