# Overrides of JOPATConfig.<preset>(); any JOPATConfig field may be given (model.depth=1, ...).
preset: tiny                  # tiny (CPU) | paper (the real encoders) | paper_architecture (same shapes, no weights)
variant: joint
action_dim: null              # null: from the data's actions (Meta-World: 4); a value is checked against the data
