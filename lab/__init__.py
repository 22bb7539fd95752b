"""Code that composes several services, outside every service's room: the offline harnesses and studies
(the executor's round trip, the tool estimator's evaluation, the label-efficiency study), the end-to-end
demo, the benchmarks and the generation of simulated data sets. `lab` may import any service; no service
and nothing in `shared/` imports `lab` (tests/test_layout.py).
"""
