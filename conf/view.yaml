# hmt view data=<folder of lap logs> [checkpoints=<folder>] [zone_spec=<file>] [host=127.0.0.1] [port=8780]
# hmt view data=<folder> export=<lap file name> out=<file.mp4>
# The lap browser (docs/view.md): a local web app over the lap logs of `data`: the lap list, each lap's
# frames, steering and zones, labelling (saved to the zone spec the editor reads), with checkpoints the
# MCN's task and each servant's steering. Lap logs are only read.
defaults:
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - override hydra/job_logging: stdout
  - _self_
laps: ???                 # a folder of hmt-lap files (data=<folder> on the command line is the same)
checkpoints: null         # a folder of checkpoints (mcn + the servants): overlay their output on each lap
zone_spec: null           # the zone spec that labelling reads and saves (null: <data>/zones.yaml); hmt edit zone_spec=...
host: 127.0.0.1           # loopback; another address serves the pages (and labelling) beyond this machine
port: 8780                # 0: any free port
export: null              # a lap's file name: write it as an H.264 MP4 with its steering drawn (out=...), no server
out: null                 # export: the .mp4 to write
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .
