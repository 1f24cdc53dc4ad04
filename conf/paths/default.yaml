# Where things live. ${hmt.project:} is the checkout (or the current folder for an installed wheel).
root: ${hmt.project:}
data_dir: ${oc.env:HMT_DATA,${.root}/data}        # simulated laps and their hmt-frames files
output_dir: ${oc.env:HMT_OUTPUT,${.root}/runs}    # run folders, mlflow.db and MLflow artifacts
run_dir: null                                     # null: Hydra's run folder
