"""What occgen reads from its users: COCO annotations and their masks (:mod:`.coco`, :mod:`.rle`),
the objects folder and its packed cache (:mod:`.objects`, :mod:`.objectpack`), images decoded within
limits (:mod:`.imageio`), a user's files read safely (:mod:`.userfiles`) and the face sources
(:mod:`.faces`, one module a format)."""
