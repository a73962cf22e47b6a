"""dmarl.viz"""
