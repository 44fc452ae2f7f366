"""The perception stage: camera frames and a prompt to the container's partial point cloud.

Entry point `stage.perceive`; backends in `backends/`; the paper's crop in `crop`; metrics
against ground truth in `quality`. Nothing heavy is imported here, because the root config
imports `perception.config` on every command.
"""
