"""ehs_ros: hardware-in-the-loop ROS 2 stack for electro-hydraulic servo control.

The ROS-free core (model, laws, derivative sources, simulator, metrics) lives in this
package's plain modules; ``ehs_ros.nodes`` only wires topics and parameters to it.
"""

__version__ = "0.1.0"
