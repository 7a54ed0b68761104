"""The synthetic-data generator: rendered scenes and cut-and-paste images, written as BOP splits.

It sits beside :mod:`e2e_segpose.data`, above it: it writes its splits with ``data``'s BOP
writers, and reads them back (a pasted split's source) with its readers; nothing of ``data``
imports it. Only the ``segpose`` subcommands (``synth``, ``paste``, ``demo``) import it in the
package. Which module does what; each imports only modules listed above it, so there are no
circles:

Rendering
    ``atlas``           packing silhouette boxes into atlas pages (no GL)
    ``render``          headless pyrender: RGB, depth, instance labels, full silhouettes

Scenes
    ``embedded``        the six default procedural objects
    ``backgrounds``     procedural or image-folder backgrounds
    ``scene_sampling``  one image's objects, poses (uniform or upright), occlusion profile, lighting

Splits
    ``split_writer``    what rendered and pasted splits share: numbering and seeds, the settings record,
                        per-scene manifests, resume (``write_split``)
    ``generate``        ``segpose synth``: ``SynthSettings``, image jobs and workers, ``generate_split``
    ``paste_source``    a BOP split's candidate instances, cut out by their masks or rendered ones
    ``paste_transforms`` the pose of a pasted object or foreground and the warp of its patch
    ``paste``           ``segpose paste``: ``PasteSettings``, composition, ``paste_split`` (the paper's
                        LM-O / YCB-V training data)
"""
