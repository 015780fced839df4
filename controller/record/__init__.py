"""What a run leaves behind: the flight log, the rerun recording and the result JSON.

Uses the layers below it (core, model, optim) and nothing that flies.

- :mod:`controller.record.flight_log`  JSON-lines flight log, flushed per record; a tolerant reader.
- :mod:`controller.record.viz`         the rerun recording of a planner run or a flown mission.
- :mod:`controller.record.report`      the result JSON and the evaluation of a flown configuration.
"""
