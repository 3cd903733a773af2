"""LightningModules: the training loops for the Teacher and the Student's two modes."""
from n2n.training.modules import NetModule, NonFiniteLossError, StudentFinetuneModule, StudentPretrainModule, TeacherModule

__all__ = ["TeacherModule", "StudentPretrainModule", "StudentFinetuneModule", "NonFiniteLossError"]
