"""The pipeline's stages as the recorder and replay both run them.

`table` says, per stage, what it calls, how its inputs are gathered from a log, what it is passed
and how its outputs are logged; `call` is the one wrapper every call goes through (digest, time,
status, stage record); `outputs` writes a stage's result to a log and reads it back;
`resources` loads what the stages are passed (weights, demos, the arm, detector models) once.
The recorder (`ballpit.record.runner`) runs the stages live, `ballpit.replay` from a log.
Nothing is imported here: the table imports the pipeline (and torch).
"""
