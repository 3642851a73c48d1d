"""Layer 5, recording and viewing a run (docs/recording.md): MCAP in every mode, Rerun live or saved,
replay, report. It may import the pure core, config, common, bus and engines (never the processes:
the recorder process imports this package, not the other way round).

* ``topics``: the MCAP topics and their JSON Schemas, and how a bus message becomes records;
* ``mcap_io``: the MCAP writer (chunked, zstd) and a reader with a recovery path for a truncated file;
* ``derive``: per-step assembly (true gaps) and the events derived from the stream;
* ``rerun_sink``: Rerun logging (``sim_time`` timeline, entity paths, default blueprint);
* ``recording``: one pipeline from bus payloads to MCAP + Rerun, shared by ``inprocess`` and the
  recorder process;
* ``viewer``: the ``--rerun`` targets and the web viewer served through the ``rerun`` CLI on 127.0.0.1;
* ``serve``: ``testbed viewer RUN``, a finished run in the web viewer;
* ``replay`` and ``report``: ``testbed replay RUN.mcap`` and ``testbed report RUN``.

Only this package and ``testbed/procs/recorder.py`` import ``mcap`` and ``rerun``.
"""
