"""Vision: the target's four dots in an image -> the visual features and interaction matrices of
the controller's four tasks (see vision.pipeline.VisionPipeline and the README's vision section)."""
