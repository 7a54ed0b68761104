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
    ``generate``        ``segpose synth``: settings, image jobs and workers, resume, the split writer
    ``paste``           cut-and-paste training images from a BOP split (the paper's LM-O / YCB-V data)
"""
