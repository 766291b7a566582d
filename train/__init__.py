"""The learning side: reads only capsprep's stores and schemas, never the devkit's tables."""
