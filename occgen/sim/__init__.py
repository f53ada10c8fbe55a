"""The simulation: the move sets (:mod:`.moves`), the face template and its occlusion measures
(:mod:`.template`), where occluders are placed (:mod:`.placement`), a scene drawn and labelled
(:mod:`.scene`) and the camera model that renders its views (:mod:`.camera`).  Pure NumPy and
OpenCV: no files, no output."""
