"""Vision: the feature front end and the neighbour's relative pose (pure numpy cores).

One job per module, in the order a camera frame goes through them:

- :mod:`~agent.vision.features`: extraction, spread selection, PCA compression, feature
  frames (the sender's side of the link), with its SIFT :mod:`~agent.vision.dog` (the fast
  front end ``sift`` and its compiled stages :mod:`~agent.vision.sift_kernels`; the
  reference detector's loop :mod:`~agent.vision.dog_kernels`);
- :mod:`~agent.vision.match`: a neighbour's frame against the agent's own features;
- :mod:`~agent.vision.neighbour_pose`: the entry point :func:`estimate_neighbour` (the
  policy: which models, which candidate, which scale) and its result;
- :mod:`~agent.vision.view`: what is known about a view besides its pixels (``ViewInfo``)
  and its horizontal frame;
- :mod:`~agent.vision.homography`: the planar model (homography decomposition,
  gravity-aware ground prefilter, robust ground plane);
- :mod:`~agent.vision.upright`: the gravity-aware 3-point solver and refinement;
- :mod:`~agent.vision.scale`: the metric scale from both altitudes;
- :mod:`~agent.vision.relpose`: the robust 5-point relative pose (LO-RANSAC), with its
  minimal solver :mod:`~agent.vision.quest` and compiled loops
  :mod:`~agent.vision.ransac_kernels`;
- :mod:`~agent.vision.epipolar`: rays, Sampson error and triangulation shared by all.
"""
