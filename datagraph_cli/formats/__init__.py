"""The file formats datagraph writes and reads, one typed model (pydantic) per format, shared by its
writer and its reader:

* ``graph`` : a store's ``graph.json`` (nodes, edges, provenance) and ``info``'s summary of it;
* ``scene`` : the simulator's ``<stem>_scene.json`` (rooms, corridor, labelled objects);
* ``answers``: the JSON lines of ``query-near`` / ``query-path`` / ``query-all --json`` (node rows,
  route summaries, aggregates);
* ``report``: the JSON object of ``datagraph eval --json``.

Rules of every model: fields are a public interface (added freely, renamed never); a field older
files lack has a default, so every file written before it still loads; numbers are finite (NaN and
Infinity are refused where a file is read and never written: JSON is dumped with ``allow_nan=False``);
a field a newer version adds is kept as it is (``extra="allow"``), while the writer's own output
declares every field it writes (tests check that a built store has no undeclared field). The JSON
Schema of each format is generated from these models into ``docs/schemas/`` (``python -m
datagraph_cli.formats.schemas docs/schemas``; a test keeps the files current).
"""
