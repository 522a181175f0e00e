"""System identification of a rig from its own recorded runs, pure numerics.

`runs.Segment` is one recorded run (encoder, torque, camera samples as arrays); the fits
take segments and return result objects: `frame.fit_frame` (J_f, Coulomb per direction,
viscous), `ball.fit_geometry` (frame offset, pivot, path residual), `ball.fit_rolling`
(the ball's rolling damping), `rim.fit_rim` (a measured polyline -> the rim's cosine
series); `predict` runs the model's ball equation driven by the measured frame motion
(`bfly replay`). No file formats here (the readers are `tools.run_files`).
"""
