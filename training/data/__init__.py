"""The synthetic data engine: meshes (procedural shapes, registry meshes), the training zoo and
its split, appearance, full scenes, training samples and the torch dataset.

    meshes      procedural shapes, zoo records, the split by mesh
    registry    permissively licensed meshes from pinned packages, normalised and cached
    zoo         the training zoo (`build_zoo`, the held-out family) and its `prepare` command
    appearance  textures, colours and lights
    scene       full RGB-D observations: clutter, occluders, sensor noise
    sample      one training sample: camera, poses, the crop the refiner sees
    dataset     the torch Dataset over the zoo, with a curriculum
"""
