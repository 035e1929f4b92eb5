"""The LiDAR sequence simulator (docs/SIMULATOR.md): ``simulate.simulate_sequence`` writes a
SemanticKITTI-layout sequence with ground-truth boxes. The pieces: sensors (profiles), geometry
(paths), world (ground, labels), objects (shapes), raycast (culling and intersections), traffic
(motion), scenes (scenarios)."""
