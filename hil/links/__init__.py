"""The HIL's links: CAN transports, slcan on a pseudo-terminal, the radio link proxy."""
