# Where runs write; relative to the folder train.py is started from, and gitignored.
root_dir: ${oc.env:HOE_ROOT,.}
data_dir: ${paths.root_dir}/data
output_dir: ${paths.root_dir}/outputs
