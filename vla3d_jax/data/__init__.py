"""3D embodied instruction data: episode schema, annotation, templates, shards, loader."""
