# yaml-language-server: $schema=pipeline.schema.json
# The smoke pipeline: a pose source, a rigid transform, the recorder and the rerun mirror.
#   pbd launch pipelines/smoke.yaml --duration 10 --rerun save
name: smoke
cell: smoke
router: {port: 0}            # a free port on 127.0.0.1
nodes:
  source:                    # pose on a circle, 50 Hz, its own sim clock
    type: smoke:SOURCE
    params: {tick_hz: 50.0, radius: 0.2, omega: 1.0}
    restart: on-failure
    max_restarts: 3
  transform:                 # T_base_world applied to the source's pose
    type: smoke:TRANSFORM
    inputs: {pose: source/pose}
    params: {offset: [0.5, 0.0, 0.1], yaw: 0.3, frame: base}
    restart: on-failure
  recorder:                  # every stream -> recordings/smoke/<timestamp>/run.mcap
    type: recorder
    restart: on-failure
  rerun:                     # every stream -> rerun (save: run.rrd next to the MCAP)
    type: rerun_mirror
    params: {mode: save}
    required: false
