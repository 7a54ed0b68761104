"""Data: BOP-format I/O, augmentation and grid targets (the synthetic-data generator: :mod:`e2e_segpose.synth`).

Which module does what; each imports only modules listed above it, so there are no circles:

In memory and checks
    ``sample``          :class:`~e2e_segpose.data.sample.Sample` / ``Instance``: one annotated image
    ``checks``          camera matrix, pose, sample and image-size checks (``ValueError`` naming the argument)
    ``workers``         worker processes (synthesis, data loading): Ctrl-C left to the parent, die with it

BOP files (millimetres on disk, metres in memory), readers and writers side by side
    ``bop_files``       JSON read / atomic write, atomic bytes, temp-file cleanup, the mm unit
    ``image_io``        RGB image and mask files: read and encode
    ``bop_models``      a ``models`` folder: PLY meshes and ``models_info.json``, read / write / copy
    ``bop_scene``       a scene folder: ``scene_camera`` / ``scene_gt`` / ``scene_gt_info`` entries,
                        ``SceneWriter`` and ``read_scene``, ``rgb/`` and ``mask_visib/`` files
    ``bop_dataset``     a split as samples: ``BopDataset`` reads, ``write_split`` writes

Training inputs
    ``resize``          a sample resized to the network input, ``K`` and masks kept consistent
    ``augment``         luminance, noise, affine and erasing augmentation
    ``targets``         grid targets for the two network streams, median-frequency class weights
    ``tensors``         NumPy image to network tensor
"""
