"""rewire-ray: the Ray backend of `rewire run CONFIG --ray ADDRESS`.

`rewire run` starts `python -m rewire_ray --address ADDRESS` and feeds it the runs of its sweep,
one JSON line each, as their clean runs finish; this driver submits every run as one Ray task
(`run_one`: a `rewire run-one` subprocess on whichever node has the CPUs) and prints one JSON
line when the task has ended. Node or worker loss makes Ray rerun the task (`--retries`); a run
that fails by itself is reported, not retried, as on the local backend. The protocol is
documented in crates/rewire/src/experiment/ray.rs; the setup in docs/ray.md.
"""
