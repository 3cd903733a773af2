"""Deployment: the streaming Navigator, Pure Pursuit, export, closed-loop simulation, bench."""
from n2n.deploy.navigator import Navigator
from n2n.deploy.spec import NavigatorSpec
from n2n.deploy.pure_pursuit import PurePursuit, PurePursuitParams

__all__ = ["Navigator", "NavigatorSpec", "PurePursuit", "PurePursuitParams", "run_closed_loop",
           "export_policy"]


def __getattr__(name: str):
    # the simulator and the exporters load on first use: `import n2n.deploy` stays light
    if name == "run_closed_loop":
        from n2n.deploy.closed_loop import run_closed_loop
        return run_closed_loop
    if name == "export_policy":
        from n2n.deploy.export import export_policy
        return export_policy
    raise AttributeError(f"module 'n2n.deploy' has no attribute {name!r}")
