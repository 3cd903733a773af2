"""LightningModules: the training loops of the Teacher, the Student's two modes, and a network with its own loss."""
from n2n.training.modules import NetModule, NonFiniteLossError, StudentFinetuneModule, StudentPretrainModule, TeacherModule

__all__ = ["NetModule", "NonFiniteLossError", "StudentFinetuneModule", "StudentPretrainModule", "TeacherModule"]
