"""Experiments as commands: laxity envelopes, passive flexion, knee-simulator gait, the
dynamic-MRI protocol and condition sweeps (ACL, graded PCL, hamstring force), each a plain
function from a base model to files (CSV tables, PNG figures, a JSON summary) in an output folder.

Modules: :mod:`.runner` (model sources, one condition x case run, parallel map),
:mod:`.laxity` (envelopes vs the literature), :mod:`.motions` (passive flexion, gait, dynamic MRI),
:mod:`.sweeps` (condition lists and the gait sweeps), :mod:`.study` (the studies' figures side by
side), :mod:`.cli` (the ``kneeprep experiment`` sub-commands).  See docs/experiments.md.
"""
