"""File formats: light files, images, capture sets, result groups, scenes, exports."""
