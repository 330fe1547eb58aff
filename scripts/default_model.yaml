# The shipped default model's recipe, on top of `--preset cpu-small` (see train_default_model.sh).
# Fields come from scripts/default_model_data.sh: 36 training fields of 9 presets and 5 sensors.
data:
  num_points: 2048
  segment_labels: offset        # every field's rows are its own SLC classes
loss:
  pool_negatives: 0             # negatives are the other tuples of the batch ...
  cross_sequence_negatives: true  # ... from the same field and from the other one (fields differ)
train:
  batch_tuples: 16
  batch_sequences: 2            # 8 tuples from each of two fields: same-field hard negatives
  max_steps_per_epoch: 40       # 640 tuples per epoch
  epochs: 400
  patience: 40
  lr: 0.001
  threads: 1
  seed: 0
