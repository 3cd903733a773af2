# Beyond the paper: the Teacher's future-waypoint tokens are masked with probability 0.5 in
# training, so its embedding must carry what the frames and the narration say.
extends: ../narrate2nav.yaml
name: waypoint_dropout
teacher: {waypoint_dropout: 0.5}
