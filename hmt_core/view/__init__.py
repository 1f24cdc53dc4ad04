"""The lap browser (`hmt view data=<folder>`): a local web app over a folder of hmt-lap files.

- `laps`: the lap list, a lap's series and frames, the zone spec the labelling page reads and saves;
- `overlay`: with checkpoints, the MCN's task and every servant's steering over a lap (torch);
- `video`: H.264 MP4s of a lap with the pilot's steering drawn on the frames (imageio-ffmpeg);
- `server`: the Starlette app (plain HTML + vanilla JS from ``static/``, no build step).

Nothing here writes a lap log: frames are only read, and labelling writes the editor's zone spec
(docs/lap-log.md, "Zone spec") atomically beside them. docs/view.md.
"""
