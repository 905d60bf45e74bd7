"""Built-in scenario generator (docs/generator.md): the stand-in for CARLA.

meshes (triangles with surface classes) → world (static streets) → scenarios (actors, threat,
witnesses) → traffic (IDM) + expert (TTC brake) → sensors + shading (Open3D ray casting) →
simulate (one Trial) → generate (`mmcd-data generate`, one MCAP per trial); the frame loop
(drive) takes any policy (policies), and episode runs one closed-loop episode to its outcome.
"""
