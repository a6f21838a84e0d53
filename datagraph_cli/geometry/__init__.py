"""The geometry layer: what a node's point cloud shows, in numbers, for every part that reads clouds.

- ``floor``: THE floor/ceiling estimator (a fitted floor plane, the ceiling above it, heights above
  the floor). The builtin analyst measures from it, the renderer draws heights from it and the
  segmenter takes the sensor's height from it, so a node's summary text and its views agree.
- ``measure``: measuring a node's cloud (extent, floor areas, objects, clearance) into
  ``Measurements``, and ``summary_text``, the few sentences the analyst and an LMM read.
- ``cloud`` (cleaning: finite points, isolated outliers), ``grid`` (the 5 cm floor-plan grid's
  morphology, labelling and distances), ``walls`` (straight wall runs), ``objects`` (one object's
  size, posture, shape, person-sized or not), ``clearance`` (the gap a robot's way across offers).

Geometry only: no file, no question, no picture. It depends on numpy and scipy, and nothing in it
imports the rest of the package; ``backends``, ``render`` and ``build`` import it.
"""
