"""The embedded simulator and what is made with it: a 2-D social-navigation world (`world`,
`scenarios`, a social-force `crowd`, a socially aware `expert`, an egocentric pinhole `camera`;
numpy only), the template narrator of its ground truth (`template_narration`) and the generator
that writes its episodes as a GNM-format dataset (`synth`, `n2n data synth`).

    ep = make_episode("crowd", seed=3)            # n2n.sim.scenarios
    cam = CameraModel.default((72, 96))           # n2n.sim.camera
    while not ep.done:
        ep.step(*expert_action(ep))               # n2n.sim.expert
        frame = ep.render(cam)                    # uint8 (H, W, 3)

Kept import-free on purpose (`n2n data synth` joins the command line from here): each name is
imported from the module that defines it.
"""
