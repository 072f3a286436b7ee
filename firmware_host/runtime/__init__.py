"""What both services need from the operating system; imports no CAN and no Zenoh."""
