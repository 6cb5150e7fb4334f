"""dcmik: inverse kinematics of many-joint robot arms with learned recurrent forward models."""

__version__ = "0.1.0"
