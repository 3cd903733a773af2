description: "Narrate2Nav: a Teacher with future frames, waypoints and narrations distilled into an RGB-only Student (teacher -> pretrain -> finetune)."
params: {}
