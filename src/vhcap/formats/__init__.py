"""File and wire formats, the interfaces between processes and stages: messages (wire, messages), recordings,
takes, BVH, video in, key files, and the voxel grid hulls are stored on with their run-length format."""
