"""services: thin processes over Zenoh around the pure logic of the other packages."""
