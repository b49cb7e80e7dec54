"""A qemu guest with the vivid virtual V4L2 camera, for tests that need a real /dev/video0."""
