# @package _global_
# The zoo: which model is the classifier, and which servant serves each driving task. zoo=paper (the
# default) is the paper's networks as its prose describes them: the MCN, and each task's own servant as its
# plugin registers it (srn_zone1..5 for the five zones; a plugin's task brings its own).
#   zoo=lean: the lean hierarchy of issue 26 (conf/zoo/lean.yaml)
classifier: mcn      # the classifier's model name (in a checkpoint folder: <name>.safetensors)
servants: {}         # driving task name -> servant model name, for the tasks whose servant is not the plugin's
zoo_suffix: ""          # the demo's output folder: runs/<schedule>
