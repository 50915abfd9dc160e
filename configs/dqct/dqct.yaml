# Train BLCT on a scenario and evaluate it on the scenario's 100 fixed test instances.
#   python examples/dqct.py +scenario=left                       # BLCT (QP lower level)
#   python examples/dqct.py +scenario=left lower.gradient=implicit
#   python examples/dqct.py +scenario=left lower=none            # plain-RL baseline
#   python examples/dqct.py +scenario=left lower=nls             # NLS lower level (theseus extra)
#   python examples/dqct.py +scenario=left robot=go1_trot        # the trotting Go1's footprint
#   python examples/dqct.py +scenario=left mode=eval checkpoint=runs/.../checkpoints/best.pt
defaults:
  - lower: qp
  - train: default
  - sim: default
  - robot: go1_box     # the robot body (sim.team.robot_length / robot_width): go1_box | go1_trot
  - locomotion: go1    # the training world (domain-randomised Go1 tracking); ideal: exact
  - _self_

mode: train          # train | eval
checkpoint: null     # mode=eval: the checkpoint to evaluate
eval_use_checkpoint_config: false  # mode=eval: evaluate the checkpoint with its own lower
                     # level and network even where the command line asks for others
resume: null         # a run folder (or its checkpoints/last.pt) to continue training:
                     # the run's stored config is used; only train.total_steps, threads,
                     # device and eval.* may differ, anything else needs resume_force=true
resume_force: false  # resume even where the command line changes the run's config
seed: 0
device: cpu          # cpu | cuda
threads: 1           # torch (and compiled-kernel) threads; >1 only on an otherwise idle machine
eval:
  enabled: true
  gif: true          # write a GIF of one test episode
  instances: null    # evaluate on the first k test instances only (null: all 100)
  worlds: [ideal, go1]  # locomotion presets the test splits are also run under (eval.json "robustness")
  splits: [standard, hard]  # test splits of the robustness evaluation
  noise_seeds: 3     # seeds of the locomotion noise in every non-ideal world

hydra:
  run:
    dir: runs/${oc.select:scenario.name,none}/${lower.name}-${lower.gradient}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${oc.select:scenario.name,none}-${lower.name}-${lower.gradient}-seed${seed}
  job:
    chdir: false
  job_logging:  # the console shows the job's lines as they are; dqct.log adds time and source
    formatters:
      plain:
        format: "%(message)s"
    handlers:
      console:
        formatter: plain
