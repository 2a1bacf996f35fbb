"""selfdreamer-secure: the operator's certificate authority for a SelfDreamer deployment.

    selfdreamer-secure init DIR --edges edge-1,edge-2 [--host NAME ...] [--days N]
    selfdreamer-secure add-edge DIR EDGE_ID [--days N]
    selfdreamer-secure revoke DIR EDGE_ID | --weights-key
    selfdreamer-secure show DIR

`pki` makes the keys, certificates and folders (the layout is described in
`selfdreamer.common.identity`, which reads one bundle folder back); `cli` is the command line.
"""
