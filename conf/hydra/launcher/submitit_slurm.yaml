# One SLURM job per sweep job (a table row) through the submitit launcher plugin:
#   pip install -e ".[slurm]"        # hydra-submitit-launcher==1.2.0; local runs never need it
#   python -m amm_lightning.ablation sweep hybrid hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=4 hydra.launcher.tasks_per_node=4 \
#       trainer=ddp trainer.devices=4
# Without the override a multirun uses Hydra's basic launcher (sequential, in this process).
# Keys are the plugin's SlurmQueueConf (1.2.0); anything else sbatch takes goes into
# additional_parameters (e.g. {mail-user: me@site, mail-type: END}).
# A time-out: submitit (1.5) signals USR2 signal_delay_s before the limit and requeues the
# task (at most max_num_timeout times); the requeued task runs the same job in the same run
# folder, and under SLURM ckpt_path=null resumes from its newest checkpoint (train.py), so
# at most callbacks.model_checkpoint.every_n_train_steps steps are redone.
# Checked without a cluster (fake sbatch/srun on PATH): two rows -> one 2-task array script.
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 4320          # 72 h: the paper's VAE schedule on one node
cpus_per_task: 8           # = data.num_workers (one loader process per core)
gpus_per_node: 1
tasks_per_node: 1          # one task per GPU (Lightning DDP reads the SLURM variables)
mem_gb: 64
nodes: 1
name: ${task_name}
stderr_to_stdout: false
partition: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120        # SIGUSR1 this many seconds before the time limit
max_num_timeout: 3         # requeues on time-out per row
additional_parameters: {}
array_parallelism: 32      # rows running at once
setup: null                # shell lines before srun, e.g. ["module load cuda", "source .venv/bin/activate"]
