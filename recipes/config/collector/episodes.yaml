init_random_frames: 50  # no planning before 50 transitions (the authors' setting)
frames_per_batch: ${env.max_steps}  # one batch ~ one episode
