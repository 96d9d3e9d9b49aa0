"""The bus: the wire protocol, the bridge that hosts sims on it, and the clients that turn it back
into Gymnasium envs. Nothing here is needed to fly a sim in-process (see ``sim``)."""
