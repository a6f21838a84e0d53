"""eval: measure how well a datagraph answers, against a simulated building's ground truth.

``truth.py`` (the scene file, the odometry frame aligned to the ground truth, which node owns which
labelled object), ``questions.py`` (question sets in YAML or JSON, the default set from the scene's
labels), ``score.py`` (the metrics), ``run.py`` (``evaluate``: ask and score), ``report.py`` (the
table and the Markdown report). ``datagraph eval`` is its command line; docs/eval.md its manual.
"""
